"""Fuzz (hypothesis, derandomised): mutated DNGs through `tonemap` and `ingest`, mutated
`exiftool -json` sidecars through `ingest`, mutated manifests through `status` and a stage
that reads them. Every case succeeds, or exits 2 with one line and writes nothing."""

import json
import shutil
from pathlib import Path

import pytest
from conftest import run_cli
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_dng import NO_TAGS, SIDECAR, SIDECAR_STYLES, _write

CASES = settings(
    max_examples=40,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


def check(result, nothing_written) -> None:
    """Success, or exit 2 with one `rawtool: error:` line and `nothing_written()` true."""
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("rawtool: error: "), result.stderr
        assert nothing_written()


def make_raw_folder(root: Path) -> Path:
    """raw/ with three small GRBG DNGs, the first without tags and with an exiftool sidecar."""
    raw = root / "raw"
    raw.mkdir(parents=True)
    _write(raw / "a.dng", cfa_pattern="GRBG", **NO_TAGS)
    (raw / "a.json").write_text(json.dumps([SIDECAR | SIDECAR_STYLES["exiftool -json"]]))
    for name in ("b", "c"):
        _write(raw / f"{name}.dng", cfa_pattern="GRBG")
    return raw


def no_stage_written(root: Path, stage: str):
    return lambda: not (root / stage).exists() and not [p for p in root.iterdir() if p.name.startswith(".")]


@pytest.fixture(scope="module")
def sample(tmp_path_factory) -> Path:
    """raw/ (`make_raw_folder`) and, beside it, a scene ingested from it."""
    root = tmp_path_factory.mktemp("fuzz")
    raw = make_raw_folder(root / "sample")
    shutil.copytree(raw, root / "ingested" / "raw")
    assert run_cli("ingest", root / "ingested", "-q").exit_code == 0
    return root


# -- byte mutations of a DNG ------------------------------------------------------------------------
BYTE_MUTATION = st.one_of(  # positions wrap around the file's length; "huge" lands in its first KB
    st.tuples(st.just("flip"), st.integers(0, 1 << 20), st.integers(0, 7)),
    st.tuples(st.just("truncate"), st.integers(0, 1 << 20), st.just(0)),
    st.tuples(st.just("zero"), st.integers(0, 1 << 20), st.integers(1, 4096)),
    st.tuples(st.just("random"), st.integers(0, 1 << 20), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("huge"), st.integers(0, 1020), st.sampled_from([0xFFFFFFFF, 0x7FFFFFFF])),
)


def mutate(data: bytes, mutations) -> bytes:
    """`data` after each damage in turn: a bit flip, a truncation, a zeroed or random span, or
    a huge 32-bit value (IFD counts and offsets live in a DNG's first bytes)."""
    out = bytearray(data)
    for kind, at, arg in mutations:
        at = at % max(len(out), 1)
        if kind == "flip" and out:
            out[at] ^= 1 << arg
        elif kind == "truncate":
            del out[at:]
        elif kind == "zero":
            out[at : at + arg] = bytes(len(out[at : at + arg]))
        elif kind == "random":
            out[at : at + len(arg)] = arg
        elif kind == "huge" and len(out) >= at + 4:
            out[at : at + 4] = arg.to_bytes(4, "little")
    return bytes(out)


@CASES
@given(mutations=st.lists(BYTE_MUTATION, min_size=1, max_size=3))
def test_mutated_dngs_tonemap_or_fail_in_one_line(sample, tmp_path_factory, mutations):
    folder = tmp_path_factory.mktemp("t")
    source, out = folder / "x.dng", folder / "x.png"
    source.write_bytes(mutate((sample / "sample" / "raw" / "b.dng").read_bytes(), mutations))
    check(run_cli("tonemap", source, "-o", out), lambda: not out.exists())


@CASES
@given(mutations=st.lists(BYTE_MUTATION, min_size=1, max_size=3))
def test_mutated_dngs_ingest_or_fail_in_one_line(sample, tmp_path_factory, mutations):
    root = tmp_path_factory.mktemp("i") / "scene"
    shutil.copytree(sample / "sample" / "raw", root / "raw")
    dng = root / "raw" / "b.dng"
    dng.write_bytes(mutate(dng.read_bytes(), mutations))
    check(run_cli("ingest", root, "-q"), no_stage_written(root, "ingest"))


# -- JSON mutations of sidecars and manifests -------------------------------------------------------
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63) | st.floats() | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=8,
)


_PATH = st.lists(st.integers(0, 40), min_size=1, max_size=3)  # indices into keys and items, wrapping
JSON_MUTATION = st.one_of(
    st.tuples(st.just("replace"), _PATH, JSON),
    st.tuples(st.just("delete"), _PATH, st.none()),
    st.tuples(st.just("cut"), st.integers(0, 4000), st.none()),
)


def mutate_json(text: str, mutation) -> str:
    """A JSON document with a value (at a path of indices into its keys and items) replaced or
    deleted, or its text cut short; ValueError where `text` is no JSON."""
    kind, where, value = mutation
    if kind == "cut":
        return text[: where % max(len(text), 1)]
    doc = json.loads(text)
    parent, key = None, None
    node = doc
    for index in where:
        if isinstance(node, dict) and node:
            parent, key = node, list(node)[index % len(node)]
        elif isinstance(node, list) and node:
            parent, key = node, index % len(node)
        else:
            break
        node = parent[key]
    if parent is None:
        return json.dumps(value)
    if kind == "delete":
        del parent[key]
    else:
        parent[key] = value
    return json.dumps(doc, allow_nan=True)


def mutated_json(text: str, mutations) -> str:
    """`text` after each JSON mutation in turn (those after a cut, which leaves no JSON, are void)."""
    for m in mutations:
        try:
            text = mutate_json(text, m)
        except ValueError:
            break
    return text


@CASES
@given(mutations=st.lists(JSON_MUTATION, min_size=1, max_size=3))
def test_mutated_sidecars_ingest_or_fail_in_one_line(sample, tmp_path_factory, mutations):
    root = tmp_path_factory.mktemp("j") / "scene"
    shutil.copytree(sample / "sample" / "raw", root / "raw")
    sidecar = root / "raw" / "a.json"
    sidecar.write_text(mutated_json(sidecar.read_text(), mutations))
    check(run_cli("ingest", root, "-q"), no_stage_written(root, "ingest"))


@CASES
@given(mutations=st.lists(JSON_MUTATION, min_size=1, max_size=3))
def test_mutated_manifests_read_or_fail_in_one_line(sample, tmp_path_factory, mutations):
    root = tmp_path_factory.mktemp("m") / "scene"
    shutil.copytree(sample / "ingested", root)
    manifest = root / "ingest" / "manifest.json"
    manifest.write_text(mutated_json(manifest.read_text(), mutations))
    check(run_cli("status", root), lambda: True)
    check(run_cli("tonemap", root, "-q"), no_stage_written(root, "tonemap"))
