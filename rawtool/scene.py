"""The scene directory: every path, the manifest format, fingerprints, atomic writes, staleness.

Nothing else in rawtool knows a path inside a scene. A scene is one folder:

    raw/*.dng  raw/*.json        inputs as users have them (exiftool -json sidecars optional;
                                 CR2, NEF, ARW, CRW, RAF, … beside or instead of DNGs)
    images/*.jpg                 camera images (optional): JPEG, PNG, or a phone's HEIC/HEIF
    sparse/0/  poses_bounds.npy  poses shipped with a dataset (optional), or transforms.json
                                 (nerfstudio, instant-ngp: poses from another tool)
    <stage>/manifest.json        one folder per stage, with its artifacts beside the manifest

A stage writes everything into hidden temp folders and swaps them in only when it has
finished (`StageWriter`), so an interrupted stage leaves the previous state intact. Beside
them, `.STAGE.lock` files (`rawtool.locks`) keep processes apart: a stage's writer holds its
lock exclusively, a stage reading an upstream folder holds that one's shared (`Scene.locked`).

Manifest keys (all stages): `stage`, `schema`, `rawtool_version`, `command`, `started`,
`finished` (ISO 8601 UTC), `config` (the stage's options), `inputs` (relative path →
{size, mtime_ns, sha256}), `decisions` (name → {value, why}: what the stage did or left out and
why), `timings` (name → seconds), `figures` (key numbers), `outputs` (relative paths),
`warnings` (one line each), `output` (the stage's typed record for later stages: see
`rawtool.declare.Record`), `checksums` (relative path → {size, sha256} of the artifacts later
stages verify before reading them, e.g. train's checkpoint).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import datetime
import errno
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

from rawtool import __version__, locks
from rawtool.diskspace import DiskFull, full_disk_error, require_space
from rawtool.errors import RawtoolError

MANIFEST = "manifest.json"
RESUME_KEY = ".resume_key"
SCHEMA = 2  # 2: the stage's output record under `output`
# Raw formats other than DNG, read through LibRaw (`rawtool.io.libraw`).
LIBRAW_SUFFIXES = (".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".raf", ".orf", ".rw2", ".pef", ".srw")
RAW_SUFFIXES = (".dng",) + LIBRAW_SUFFIXES
# Camera images: those COLMAP reads, and phones' HEIC/HEIF (`rawtool.io.heic`), which it does not.
COLMAP_SUFFIXES = (".jpg", ".jpeg", ".png")
HEIF_SUFFIXES = (".heic", ".heif")
IMAGE_SUFFIXES = COLMAP_SUFFIXES + HEIF_SUFFIXES

# Artifact file names inside each stage's folder: the one place they are spelled.
ARTIFACTS = {
    "synth": {
        "cameras": "gt/cameras.json",
        "linear": "gt/linear/{view}.exr",
        "depth": "gt/depth/{view}.exr",
        "preview": "gt/preview/{view}.png",
        "mask": "gt/mask/{view}.png",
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
        # camera images turned into their raw frames' orientation, or HEIC ones as JPEG ({file}: NAME.jpg)
        "images": "images/{file}",
    },
    "bounds": {
        "bounds": "bounds.json",
        "poses_bounds": "poses_bounds.npy",
        "sparse": "sparse/0",  # points triangulated on shipped poses that came without any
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


_AT_FDCWD, _RENAME_EXCHANGE = -100, 2


def exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux's renameat2 with RENAME_EXCHANGE); False where
    the system or the file system cannot."""
    rename = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if rename is None:
        return False
    rename.argtypes = (ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint)
    if rename(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(a), None, str(b))


def swap_in(tmp: Path, final: Path, old: Path) -> None:
    """Put the folder `tmp` in place of `final` and delete what `final` held. Readers see the
    old folder or the new one, never neither (an exchange; elsewhere two renames through `old`)."""
    if old.exists():
        shutil.rmtree(old)
    if not final.exists():
        os.rename(tmp, final)
        return
    if exchange(tmp, final):
        os.rename(tmp, old)
    else:
        os.rename(final, old)
        os.rename(tmp, final)
    shutil.rmtree(old)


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

    @property
    def transforms_json(self) -> Path:
        """Poses from another tool: nerfstudio / instant-ngp / Polycam `transforms.json`."""
        return self.root / "transforms.json"

    def raw_files(self) -> list[Path]:
        """The scene's raw files (DNG, or what LibRaw reads: RAW_SUFFIXES), sorted by name."""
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

    def temp_dir(self, folder: str) -> Path:
        """The hidden folder a stage builds `folder` in (kept by an interrupted run that resumes)."""
        return self.root / f".{folder}.partial"

    def old_dir(self, folder: str) -> Path:
        """Where `folder`'s previous content goes while it is swapped out (`swap_in`)."""
        return self.root / f".{folder}.old"

    def lock_file(self, stage: str) -> Path:
        """The lock of a stage's folder(s) (`rawtool.locks`)."""
        return self.root / f".{stage}.lock"

    def swap_marker(self, stage: str) -> Path:
        """Present while a stage that writes several folders swaps them in (`StageWriter.commit`)."""
        return self.root / f".{stage}.swapping"

    def rel(self, path: Path) -> str:
        return Path(path).resolve().relative_to(self.root.resolve()).as_posix()

    def command_for(self, stage: str) -> str:
        """The command that writes a stage's folder of this scene."""
        table = stage_table()
        return table[stage].command_for(self.root) if stage in table else f"rawtool {stage} {self.root}"

    def read_manifest(self, stage: str) -> dict | None:
        """A stage's manifest (None when it has not run); a one-line error when it is not one."""
        p = self.stage_dir(stage) / MANIFEST
        if not p.is_file():
            return None
        try:
            m = json.loads(p.read_text())
            problem = manifest_problem(m, stage)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            problem = str(e)
        if problem:
            raise RawtoolError(f"{p}: corrupt manifest ({problem}); rerun `{self.command_for(stage)}`")
        return m

    def verified(self, stage: str, name: str) -> Path:
        """The path of a stage's artifact after checking it against the size and SHA-256 its
        manifest records (where it records them): a one-line error for a truncated or altered
        file (a copy cut short, a full disk)."""
        path = self.artifact(stage, name)
        recorded = self.require(stage).get("checksums", {}).get(ARTIFACTS[stage][name])
        if not path.is_file():
            raise RawtoolError(f"{path}: missing; rerun `{self.command_for(stage)}`")
        if recorded is None:
            return path
        fix = f"copy it again, or rerun `{self.command_for(stage)}`"
        size = path.stat().st_size
        if size != recorded["size"]:
            raise RawtoolError(
                f"{path}: truncated or altered ({size} bytes; its manifest says {recorded['size']}); {fix}"
            )
        if sha256_file(path) != recorded["sha256"]:
            raise RawtoolError(f"{path}: corrupt (its SHA-256 differs from the one its manifest records); {fix}")
        return path

    def require(self, stage: str) -> dict:
        """The manifest of an upstream stage, or a one-line error naming the command to run."""
        m = self.read_manifest(stage)
        if m is None:
            raise RawtoolError(f"{self.stage_dir(stage) / MANIFEST}: missing; run `{self.command_for(stage)}` first")
        return m

    # -- locks -------------------------------------------------------------------------------
    @contextlib.contextmanager
    def locked(self, writes=(), reads=()):
        """Hold the locks of the stage folders a run writes (exclusive) and of those it reads
        (shared), in pipeline order: a writer waits for the other writer and for readers of
        its folder; a reader waits for the writer only, and never sees a folder half swapped."""
        order = {name: i for i, name in enumerate(stage_table())}
        with contextlib.ExitStack() as stack:
            if not self.root.is_dir():  # nothing to keep apart yet (synth's writer locks once it made the folder)
                writes, reads = (), ()
            for names, shared in ((writes, False), ([r for r in reads if r not in writes], True)):
                for name in sorted(set(names), key=lambda n: order.get(n, len(order))):
                    what = f"{self.stage_dir(name)}/"
                    stack.enter_context(locks.hold(self.lock_file(name), shared=shared, what=what))
            yield

    def reading(self, *stages: str):
        """Shared locks on upstream stage folders for a block that reads them."""
        return self.locked(reads=stages)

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

    def activity(self, stage: str) -> list[str]:
        """Notes on a stage's folder besides its manifest: a run in progress (its lock's
        holder), or the temp folder an interrupted run left."""
        running = locks.writer(self.lock_file(stage))
        if running:
            return [f"running now: pid {running['pid']} (`{running.get('command') or '?'}`)"]
        tmp = self.temp_dir(stage)
        if not tmp.is_dir():
            return []
        resumes = (tmp / RESUME_KEY).is_file() and any(p.name != RESUME_KEY for p in tmp.iterdir())
        return [f"an interrupted run left {tmp.name}/ (rerun: it {'resumes' if resumes else 'starts afresh'})"]

    def torn(self, stage: str) -> list[str] | None:
        """The folders of a multi-folder stage whose swap was cut short (they may come from two
        runs), None when none was."""
        marker = self.swap_marker(stage)
        if not marker.is_file() or locks.writer(self.lock_file(stage)):
            return None
        try:
            return [str(t) for t in json.loads(marker.read_text())["targets"]]
        except (OSError, ValueError, KeyError, TypeError):
            return [stage]

    def state(self, stage: str) -> tuple[str, list[str]]:
        """('done' | 'stale' | 'missing', reasons) of a stage, upstream stages included, after
        the notes of `activity` on runs in progress or interrupted."""
        spec = stage_table()[stage]
        m = self.read_manifest(stage)
        activity = self.activity(stage)
        torn = self.torn(stage)
        if torn:
            folders = ", ".join(f"{t}/" for t in torn)
            activity.append(f"interrupted while swapping in {folders}: they may come from two runs")
        if m is None:
            return "missing", activity
        reasons = [] if m.get("schema") == SCHEMA else [f"written by an older rawtool (schema {m.get('schema')})"]
        if torn:
            reasons.append(f"rerun `{self.command_for(stage)}`")
        for rel in m["outputs"]:  # relative to the stage's folder (synth's raw/ and images/: to the scene's)
            if not (self.stage_dir(stage) / rel).is_file() and not (self.root / rel).is_file():
                reasons.append(f"output {rel} is gone")
        for rel, c in m.get("checksums", {}).items():
            path = self.stage_dir(stage) / rel
            if path.is_file() and path.stat().st_size != c["size"]:
                reasons.append(f"output {rel} is truncated or altered ({path.stat().st_size} of {c['size']} bytes)")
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
        return ("stale" if reasons else "done"), activity + reasons

    def status(self) -> dict:
        """Each stage's state, reasons and manifest (None when missing), in pipeline order."""
        out = {}
        for name in stage_table():
            state, reasons = self.state(name)
            out[name] = {"state": state, "reasons": reasons, "manifest": self.read_manifest(name)}
        return out


def view_key(name: str) -> str:
    """What matches a raw frame with its camera image and its pose: the view name (a file's
    stem), case-folded, so that `IMG_1234.DNG` and `img_1234.jpg` are one view."""
    return name.casefold()


def one_per_view(files: list[Path]) -> None:
    """A one-line error when two of the files are one view (stems equal but for case)."""
    seen: dict[str, Path] = {}
    for f in files:
        other = seen.setdefault(view_key(f.stem), f)
        if other is not f:
            raise RawtoolError(
                f"{f}: its name differs from {other.name}'s only in case (one view); remove or rename one"
            )


def files_line(kinds, lead: str) -> str | None:
    """One warning line `LEAD: N WHAT (a, b, …) and …` of the (files, what) `kinds` that have
    files (at most 8 named each), None when none has."""
    parts = [f"{len(f)} {what} ({', '.join(f[:8])}{', …' if len(f) > 8 else ''})" for f, what in kinds if f]
    return f"{lead}: {' and '.join(parts)}" if parts else None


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
    for shipped in (scene.poses_bounds, scene.transforms_json):
        if shipped.is_file():
            files.append(shipped)
    return files


_MANIFEST_TYPES = {
    "stage": str,
    "schema": int,
    "started": str,
    "finished": str,
    "config": dict,
    "inputs": dict,
    "decisions": dict,
    "timings": dict,
    "figures": dict,
    "outputs": list,
    "warnings": list,
}


def manifest_problem(m, stage: str) -> str | None:
    """What makes `m` no manifest of `stage` (a key missing, a value of another type), or None."""
    if not isinstance(m, dict):
        return "not a JSON object"
    for key, kind in _MANIFEST_TYPES.items():
        if key not in m:
            return f"no {key!r}"
        if not isinstance(m[key], kind) or (kind is int and isinstance(m[key], bool)):
            return f"{key}: expected {kind.__name__}"
    if m["stage"] != stage:
        return f"the manifest of {m['stage']!r}"
    if not isinstance(m.get("output"), (dict, type(None))) or not isinstance(m.get("checksums", {}), dict):
        return "output and checksums: expected objects"
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    checks = {
        "inputs": all(_fingerprint_like(v, "mtime_ns") for v in m["inputs"].values()),
        "checksums": all(_fingerprint_like(v) for v in m.get("checksums", {}).values()),
        "decisions": all(isinstance(d, dict) and isinstance(d.get("why"), str) for d in m["decisions"].values()),
        "timings": all(map(number, m["timings"].values())),
        "outputs": all(isinstance(o, str) for o in m["outputs"]),
    }
    bad = [key for key, ok in checks.items() if not ok]
    return f"{bad[0]}: malformed entries" if bad else None


def _fingerprint_like(v, *more: str) -> bool:
    """{size, sha256, …} as `fingerprint` writes it (with the integer keys `more`)."""
    if not isinstance(v, dict) or not isinstance(v.get("sha256"), str):
        return False
    return all(isinstance(v.get(k), int) and not isinstance(v.get(k), bool) for k in ("size", *more))


def allocated_bytes(folders) -> int:
    """Disk space the files under `folders` take (allocated blocks: sparse files count what they hold)."""
    files = (p for f in folders if Path(f).exists() for p in Path(f).rglob("*"))
    return sum(p.lstat().st_blocks * 512 for p in files if p.is_file())


@dataclass
class StageWriter:
    """Collects a stage's outputs in temp folders and swaps them in on `commit`.

    `targets` are folder names relative to the scene root that the stage replaces as a
    whole (its own folder, and for `synth` also `raw` and `images`). With a `resume_key`
    (a string naming the run: its options and inputs), the temp folder of an interrupted run
    with the same key is kept, and kept again if this run is interrupted (Ctrl-C, a kill, a
    full disk) once one of its `progress_files` exists, so that long work continues where it
    stopped (`resumed` tells); a different key starts afresh. Hidden files in a kept folder are
    writes the interruption cut short, and go. The writer holds the stage's lock (exclusive,
    `Scene.locked`) from its creation to its end. A write that fails for want of space (or past a
    file-size limit) ends as one line (`rawtool.diskspace`), its temp folders removed.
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
    progress_files: tuple[str, ...] = ()  # in the stage's temp folder: what a resumed run continues from

    def __post_init__(self):
        self.targets = (self.stage,) + tuple(t for t in self.targets if t != self.stage)
        self.started = utc_now()
        self._t0 = time.perf_counter()
        self.expected: int | None = None  # bytes the run will have written, where `require_space` was told
        self.scene.root.mkdir(parents=True, exist_ok=True)
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(self.scene.locked(writes=(self.stage,)))
        self._tmp = {}
        try:
            for t in self.targets:
                self._tmp[t] = self._temp_folder(t)
        except BaseException:
            self._lock.close()
            raise

    def _temp_folder(self, target: str) -> Path:
        final, old, tmp = self.scene.root / target, self.scene.old_dir(target), self.scene.temp_dir(target)
        if old.exists():  # a swap cut short: put back what was in place, or drop what was swapped out
            if final.exists():
                shutil.rmtree(old)
            else:
                os.rename(old, final)
        key = tmp / RESUME_KEY
        self.resumed = self.resume_key is not None and key.is_file() and key.read_bytes() == self.resume_key.encode()
        if tmp.exists() and not self.resumed:
            shutil.rmtree(tmp)
        elif self.resumed:
            for p in sorted(tmp.rglob(".*"), reverse=True):
                if p != key:
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
        tmp.mkdir(exist_ok=True)
        if self.resume_key is not None:
            key.write_text(self.resume_key)
        return tmp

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

    def require_space(self, need: int, what: str) -> None:
        """Refuse now, in one line, when the file system has fewer than `need` bytes free for
        `what`; a disk that fills up later is then reported with the shortfall."""
        written = allocated_bytes(self._tmp.values())
        self.expected = written + need
        require_space(self.dir(), need, what)

    def commit(self, output=None, checksums: tuple[str, ...] = ()) -> dict:
        """Write the manifest (with the stage's output record, a dataclass, under `output`, and
        the size and SHA-256 of the artifacts named in `checksums`, which readers verify with
        `Scene.verified`) and swap every temp folder in place, the stage's own last; returns the
        manifest."""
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
            "checksums": {},
        }
        for name in checksums:
            rel = ARTIFACTS[self.stage][name]
            fp = fingerprint(stage_tmp / rel)
            manifest["checksums"][rel] = {"size": fp["size"], "sha256": fp["sha256"]}
        write_json_atomic(stage_tmp / MANIFEST, manifest)
        marker = self.scene.swap_marker(self.stage) if len(self.targets) > 1 else None
        if marker is not None:
            write_json_atomic(marker, {"targets": list(self.targets)})
        for t in (*self.targets[1:], self.stage):
            swap_in(self._tmp[t], self.scene.root / t, self.scene.old_dir(t))
        if marker is not None:
            marker.unlink()
        return manifest

    def abort(self) -> None:
        for tmp in self._tmp.values():
            shutil.rmtree(tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        """Remove the temp folders of a failed run (unless a resumable run was interrupted once
        one of its `progress_files` existed), turn a full disk into its one line, release the lock."""
        try:
            if exc_type is None:
                return False
            full = exc if isinstance(exc, DiskFull) else full_disk_error(exc, self._tmp.values(), *self._sizes())
            interrupted = issubclass(exc_type, KeyboardInterrupt) or full is not None
            work = any((self.dir() / name).is_file() for name in self.progress_files)
            keep = self.resume_key is not None and interrupted and work
            if not keep:
                self.abort()
            if full is not None and keep:
                full = DiskFull(f"{full.message} (the run resumes where it stopped)")
            if full is not None and full is not exc:
                raise full from exc
            return False
        finally:
            self._lock.close()

    def _sizes(self) -> tuple[int, int | None]:
        return allocated_bytes(self._tmp.values()), self.expected
