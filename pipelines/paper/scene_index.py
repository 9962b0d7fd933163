"""Table 3 of the supplement (its scene index) for any scene folders, from the stages'
manifests and the raw files' EXIF: results/scene_index/scene_index.{csv,md}.

    python pipelines/paper/scene_index.py DIR [DIR ...]   # a scene folder, or a folder of them

Per scene: camera model, images, size, shutter speeds (1/s, as the paper writes them), ISO,
capture start and span (EXIF DateTimeOriginal of the DNGs, else of the JPEGs), registered
views, bounds, training seconds and steps, held-out PSNR. A stage not run is a dash.
"""

import json
import sys
from datetime import datetime
from pathlib import Path

import tifffile

from pipelines.paper.common import machine, results_dir, write_table
from rawtool.io.images import open_image

HEADER = [
    "scene",
    "camera",
    "images",
    "size",
    "shutter speed (1/s)",
    "ISO",
    "captured",
    "span",
    "registered",
    "near–far",
    "train s",
    "steps",
    "held-out PSNR (dB)",
]

# The paper's Table 3 (main-text and test scenes): scene, images, shutter speeds (1/s), ISO, time of day.
PAPER = [
    ("candle", 173, "45, 119", 2000, "20:21"),
    ("livingroom", 50, "1429", 800, "15:14"),
    ("stove", 106, "139, 258, 1621", 2000, "20:17"),
    ("windowlegovary", 104, "432, 16129, 16393", 500, "10:29"),
    ("gardenlights", 91, "50", 1600, "23:53"),
    ("pianotest", 103, "145, 207", 2000, "22:08"),
    ("officetest", 113, "110, 249", 2000, "17:43"),
    ("yuccatest", 102, "181, 1104", 800, "13:09"),
]
EXIF_TIME = "%Y:%m:%d %H:%M:%S"


def manifest(scene: Path, stage: str) -> dict | None:
    path = scene / stage / "manifest.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def dng_time(path: Path) -> datetime | None:
    """EXIF DateTimeOriginal (else TIFF DateTime) of a DNG, None when it has neither."""
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            exif = page.tags.get("ExifTag")
            value = (exif.value if exif else {}).get("DateTimeOriginal") or (
                page.tags["DateTime"].value if "DateTime" in page.tags else None
            )
    except (OSError, ValueError, KeyError, tifffile.TiffFileError):
        return None
    return parse_time(value)


def jpeg_time(path: Path) -> datetime | None:
    try:
        inp = open_image(path)
    except Exception:  # an unreadable JPEG has no time; the index says so with a dash
        return None
    value = inp.spec().get_string_attribute("Exif:DateTimeOriginal") or inp.spec().get_string_attribute("DateTime")
    inp.close()
    return parse_time(value)


def parse_time(value) -> datetime | None:
    try:
        return datetime.strptime(str(value).strip().rstrip("\x00"), EXIF_TIME) if value else None
    except ValueError:
        return None


def span_text(seconds: float) -> str:
    minutes, s = divmod(int(round(seconds)), 60)
    return f"{minutes}:{s:02d}"


def capture_times(scene: Path) -> list[datetime]:
    times = [t for t in map(dng_time, sorted((scene / "raw").glob("*.dng"))) if t]
    if not times:
        times = [t for t in map(jpeg_time, sorted((scene / "images").glob("*.jp*g"))) if t]
    return sorted(times)


def shutter_text(speeds) -> str | None:
    return ", ".join(f"{1 / s:.0f}" for s in sorted(speeds, reverse=True)) if speeds else None


def scene_row(scene: Path) -> list:
    """One row of the index (see HEADER)."""
    ingest, poses, bounds, train = (manifest(scene, s) for s in ("ingest", "poses", "bounds", "train"))
    frames = []
    if ingest:
        try:
            frames = json.loads((scene / "ingest" / "frames.json").read_text())["frames"]
        except (OSError, ValueError, KeyError):
            frames = []
    meta = [f.get("metadata", {}) for f in frames]
    cameras = sorted({m.get("camera") for m in meta if m.get("camera")})
    isos = sorted({int(m["iso"]) for m in meta if m.get("iso")})
    times = capture_times(scene)
    fig = ingest["figures"] if ingest else {}
    n_images = fig.get("frames", len(list((scene / "raw").glob("*.dng"))) or len(list((scene / "images").glob("*"))))
    tf = train["figures"] if train else {}
    bo = bounds.get("output") if bounds else None
    return [
        scene.name,
        ", ".join(cameras) or None,
        n_images or None,
        f"{fig['width']}×{fig['height']}" if "width" in fig else None,
        shutter_text(fig.get("shutter_speeds")),
        ", ".join(map(str, isos)) or None,
        times[0].strftime("%Y-%m-%d %H:%M") if times else None,
        span_text((times[-1] - times[0]).total_seconds()) if times else None,
        poses["figures"].get("registered") if poses else None,
        f"{bo['near']:.2f}–{bo['far']:.2f}" if bo else None,
        train["timings"].get("train_s") if train else None,
        tf.get("steps"),
        tf.get("heldout_psnr"),
    ]


def scene_folders(paths: list[Path]) -> list[Path]:
    """The scene folders among `paths` and their children (those with raw/ or images/)."""
    found = []
    for p in paths:
        candidates = [p] if (p / "raw").is_dir() or (p / "images").is_dir() else sorted(p.iterdir())
        found += [c for c in candidates if c.is_dir() and ((c / "raw").is_dir() or (c / "images").is_dir())]
    return found


def main(argv: list[str]) -> int:
    paths = [Path(a) for a in argv]
    missing = [p for p in paths if not p.is_dir()]
    if not paths or missing:
        print(f"scene_index: {missing[0] if missing else 'no folder given'}: not a folder; pass SCENES=DIR")
        return 2
    scenes = scene_folders(paths)
    if not scenes:
        print(f"scene_index: {', '.join(map(str, paths))}: no scene folders (raw/ or images/) found")
        return 2
    rows = [scene_row(s) for s in scenes]
    names = [r[0] for r in rows]
    for r, s in zip(rows, scenes):  # scenes of the same name are told apart by their parent folder
        if names.count(r[0]) > 1:
            r[0] = f"{s.parent.name}/{s.name}"
    out = results_dir("scene_index")
    paper = write_table(
        out,
        "paper_table3",
        ["scene (paper)", "images", "shutter speed (1/s)", "ISO", "time of day"],
        [list(r) for r in PAPER],
    )
    ours = write_table(out, "scene_index", HEADER, rows, note=f"Measured {machine()}; scenes under {', '.join(argv)}.")
    print(ours)
    print("The paper's Table 3 (its main-text and test scenes), beside ours:\n")
    print(paper)
    print(f"wrote {out}/scene_index.csv, scene_index.md, paper_table3.md")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
