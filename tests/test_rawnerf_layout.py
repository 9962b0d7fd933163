"""The RawNeRF dataset layout as shipped (multinerf's raw scenes), on the checked-in miniature
`tests/data/rawnerf_mini/` (made by `tests/data/make_rawnerf_mini.py`, 240 KB): DNGs with
`exiftool -json` sidecars that hold text values ("1/30" shutter speeds, "528 528 528 528"),
`poses_bounds.npy` and a clean frame of the held-out view, through ingest → poses → bounds →
train → eval --truth."""

import json
import shutil
from pathlib import Path

from conftest import run_cli

MINI = Path(__file__).resolve().parent / "data" / "rawnerf_mini"
STEPS = 250


def test_the_miniature_is_small_and_shaped_like_the_dataset():
    files = sorted(p.relative_to(MINI).as_posix() for p in MINI.rglob("*") if p.is_file())
    raw = [f"raw/IMG_{1000 + i}.{ext}" for i in range(8) for ext in ("dng", "json")]
    assert files == sorted(["hdrplus_test/merged.dng", "poses_bounds.npy", *raw])
    assert sum((MINI / f).stat().st_size for f in files) < 400_000
    record = json.loads((MINI / "raw" / "IMG_1003.json").read_text())[0]
    assert record["ShutterSpeed"] == "1/30" and record["BlackLevel"] == "528 528 528 528"


def test_the_rawnerf_layout_ingests_trains_and_evaluates_against_its_clean_frame(tmp_path):
    root = tmp_path / "mini"
    shutil.copytree(MINI, root)
    r = run_cli("ingest", root, "-q", "--json")
    assert r.exit_code == 0, r.output
    frames = json.loads((root / "ingest" / "frames.json").read_text())["frames"]
    assert all(f["metadata"]["tag_source"].startswith("exiftool sidecar") for f in frames)
    assert {f["exposure_time"] for f in frames} == {1 / 30}
    assert json.loads(r.stdout)["output"]["noise_model"] == "NoiseProfile tag"
    posed = json.loads(run_cli("poses", root, "-q", "--json").stdout)
    assert posed["output"]["source"] == "poses_bounds.npy" and posed["figures"]["registered"] == 8
    assert run_cli("bounds", root, "-q").exit_code == 0
    trained = run_cli(
        "train",
        root,
        "--holdout",
        "IMG_1000",
        "--steps",
        STEPS,
        "--time-budget",
        0,
        "--batch-rays",
        1024,
        "-q",
        "--set",
        "samples_per_ray=16",
    )
    assert trained.exit_code == 0, trained.output
    r = run_cli(
        "eval", root, "--truth", f"IMG_1000={root / 'hdrplus_test' / 'merged.dng'}", "--crop", 4, "-q", "--json"
    )
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout)
    view = json.loads((root / "eval" / "eval.json").read_text())["views"]["IMG_1000"]
    assert view["truth"].endswith("merged.dng")
    noisy, rawnerf = (view["metrics"][k]["unmasked"]["psnr"] for k in ("noisy_input", "rawnerf"))
    assert rawnerf > noisy + 2, (noisy, rawnerf)  # the field averages the burst's noise
    assert (root / "eval" / "panels" / "IMG_1000.png").is_file() and m["figures"]["rawnerf_psnr"] == rawnerf
