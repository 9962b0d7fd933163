"""Names: a scene folder and image names with spaces, non-ASCII letters and long paths through
every stage from ingest to render (COLMAP's sequential matcher included), and the views left
out of training named in one warning line."""

import json
import shutil

from conftest import copy_scene, make_scene, run_cli, small_settings

from rawtool.io import colmap


def settings(steps: int) -> list[str]:
    return [a for k, v in small_settings().items() for a in ("--set", f"{k}={v!r}")]


def test_spaces_accents_and_long_paths_through_every_stage(photos_scene, tmp_path):
    """10 views renamed `IMG é NNN …` (113 characters) in a scene folder 330 characters deep:
    ingest → poses (sequential) → bounds → train → render all work, every view registers, and
    the JPEG without a raw frame and the raw frame without a JPEG are named in one warning."""
    root = tmp_path / "dossier à espaces" / ("très long nom " * 8).strip() / ("scène démo " * 12).strip()
    copy_scene(photos_scene, root)
    name = lambda i: f"IMG é {i:03d} " + "nom très long " * 7 + "fin"  # noqa: E731
    for folder, suffix in (("images", ".jpg"), ("raw", ".dng")):
        for i, path in enumerate(sorted((root / folder).glob(f"*{suffix}"))):
            path.rename(path.with_name(name(i) + suffix))
    (root / "raw" / f"{name(9)}.dng").unlink()  # a JPEG without its raw frame
    shutil.copy(root / "raw" / f"{name(0)}.dng", root / "raw" / f"{name(10)}.dng")  # a raw frame without a JPEG
    assert len(str(root / "images" / f"{name(0)}.jpg")) > 400

    assert run_cli("ingest", root, "-q").exit_code == 0
    posed = run_cli("poses", root, "--matcher", "sequential", "-q", "--json")
    assert posed.exit_code == 0, posed.output
    assert json.loads(posed.stdout)["figures"]["registered"] == 10
    assert run_cli("bounds", root, "-q").exit_code == 0
    trained = run_cli("train", root, "--steps", 30, "--time-budget", 0, "--batch-rays", 256, "-q", *settings(30))
    assert trained.exit_code == 0, trained.output
    warnings = [ln for ln in trained.stderr.splitlines() if ln.startswith("rawtool: warning: left out")]
    assert len(warnings) == 1, trained.stderr
    assert f"images/{name(9)}.jpg" in warnings[0] and f"raw/{name(10)}.dng" in warnings[0]
    rendered = run_cli("render", root, "--path", "test", "-q", "--json")
    assert rendered.exit_code == 0, rendered.output
    assert (root / "render" / "test" / "png" / f"{name(0)}.png").is_file()
    status = json.loads(run_cli("status", root, "--json").stdout)["stages"]
    assert all(status[s]["state"] == "done" for s in ("ingest", "poses", "bounds", "train", "render"))


def test_the_sequential_pair_list_names_images_by_id(tmp_path):
    """COLMAP reads a pair list's lines split at spaces: the list holds database ids, and the
    database keeps the images' own names once matching is done."""
    scene = make_scene(tmp_path / "s", views=4, width=160, height=120)
    for i, path in enumerate(sorted(scene.images_dir.glob("*.jpg"))):
        path.rename(path.with_name(f"IMG {i:04d}.jpg"))
    names = sorted(p.name for p in scene.images_dir.iterdir())
    database = tmp_path / "database.db"
    colmap.extract_features(database, scene.images_dir, names, "SIMPLE_RADIAL", 0, {})
    assert colmap.match_features(database, names, "sequential", 0, tmp_path) > 0
    pairs = (tmp_path / "pairs.txt").read_text().split()
    assert pairs and all(p.isdigit() for p in pairs)
    import pycolmap

    with pycolmap.Database.open(database) as db:
        assert sorted(image.name for image in db.read_all_images()) == names


def test_raw_frames_and_jpegs_match_by_stem_whatever_the_case(photos_scene, tmp_path):
    """`VIEW_003.DNG` is the raw frame of `view_003.JPG` (a camera's upper-case names beside an
    app's): ingest → poses → bounds pair them, and the unmatched files on either side are named
    in one warning of `poses` and one of the views `train` reads; two files that are one view but
    for case are one line."""
    from rawtool.scene import Scene
    from rawtool.stages.views import load_views

    root = tmp_path / "s"
    copy_scene(photos_scene, root)
    for path in sorted((root / "raw").glob("*.dng")):
        path.rename(path.with_name(path.stem.upper() + ".DNG"))
    for path in sorted((root / "images").glob("*.jpg")):
        path.rename(path.with_name(path.stem + ".JPG"))
    (root / "raw" / "VIEW_009.DNG").unlink()  # a JPEG without its raw frame
    shutil.copy(root / "raw" / "VIEW_000.DNG", root / "raw" / "EXTRA_1.DNG")  # a raw frame without a JPEG

    assert run_cli("ingest", root, "-q").exit_code == 0
    posed = run_cli("poses", root, "-q", "--json")
    assert posed.exit_code == 0, posed.output
    warnings = [ln for ln in posed.stderr.splitlines() if ln.startswith("rawtool: warning: not matched")]
    assert len(warnings) == 1 and "images/view_009.JPG" in warnings[0] and "raw/EXTRA_1.DNG" in warnings[0]
    assert run_cli("bounds", root, "-q").exit_code == 0
    views = load_views(Scene(root))
    assert views.names == [f"view_{i:03d}" for i in range(9)]  # named as posed, frames of the upper-case DNGs
    assert [f["file"] for f in views.frames][:2] == ["raw/VIEW_000.DNG", "raw/VIEW_001.DNG"]
    assert "images/view_009.JPG" in views.left_out and "raw/EXTRA_1.DNG" in views.left_out

    shutil.copy(root / "raw" / "VIEW_001.DNG", root / "raw" / "view_001.dng")
    r = run_cli("ingest", root, "-q")
    assert r.exit_code == 2 and "only in case" in r.stderr and len(r.stderr.strip().splitlines()) == 1
