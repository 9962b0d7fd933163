# rawtool pipelines. From the repository root: `make -C pipelines demo` or `make -C pipelines test`.
#
# `setup` makes a local virtual environment (.venv) from the project's own files, with the
# optional Ray (the tests run `rawtool batch --executor ray` on a local cluster). It is made
# with --system-site-packages so that a torch you already have (a CUDA build, say) is kept;
# only when no torch imports does it install the CPU build $(TORCH).

ROOT   := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))..)
VENV   := $(ROOT)/.venv
PY     := $(VENV)/bin/python
RAWTOOL := $(VENV)/bin/rawtool
TORCH  ?= torch==2.13.0
TORCH_PIP_ARGS ?=
SCENES ?= $(ROOT)/scenes
DEMO   := $(SCENES)/demo
DARK   := $(SCENES)/dark
TRAIN_BUDGET ?= 170

BATCH_ARGS ?=

.PHONY: setup demo dark batch test bench clean-demo scene-index losses table2 miscalibration fig5 fig6 \
	defocus-figure paper

# The paper's results (README "Reproducing the paper"): each target writes results/NAME/
# (CSV, Markdown, PNG) and prints its table beside the paper's. They run at a reduced size on a
# CPU; FULL=1 runs the paper's scale (for a GPU machine: add TRAIN_ARGS="--device cuda").
FULL  ?=
PAPER := PYTHONPATH=$(ROOT) $(PY) $(ROOT)/pipelines/paper
FULL_FLAG := $(if $(FULL),--full,)
export TRAIN_ARGS

$(VENV)/.installed: $(ROOT)/setup.cfg $(ROOT)/pyproject.toml
	test -x $(PY) || python3 -m venv --system-site-packages $(VENV)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install $(TORCH_PIP_ARGS) "$(TORCH)"
	$(PY) -m pip install -e "$(ROOT)[dev,video,ray]"
	touch $@

setup: $(VENV)/.installed

## The main job on the embedded synthetic scene: synth → … → train → render → eval → defocus,
## then a summary (held-out PSNR of the noisy input against the render, files, pictures).
## TRAIN_BUDGET: seconds of training.
demo: setup
	$(RAWTOOL) synth $(DEMO) --preset demo --force
	$(RAWTOOL) ingest $(DEMO)
	$(RAWTOOL) tonemap $(DEMO)
	$(RAWTOOL) poses $(DEMO)
	$(RAWTOOL) bounds $(DEMO)
	$(RAWTOOL) train $(DEMO) --time-budget $(TRAIN_BUDGET)
	$(RAWTOOL) render $(DEMO) --path test --path auto --frames 24 --downscale 2
	$(RAWTOOL) eval $(DEMO)
	$(RAWTOOL) defocus $(DEMO) --planes 24 --aperture 0.6
	$(RAWTOOL) status $(DEMO)
	$(PY) $(ROOT)/pipelines/summary.py $(DEMO)

## The paper's low-light comparison on the dark preset (ISO 3200, two shutter speeds, emitters,
## a fast-shutter miscalibration): RawNeRF and the LDR-NeRF baseline trained alike, then
## `eval`'s panels (noisy input | LDR | RawNeRF | truth) and the error-against-time reports.
dark: setup
	$(RAWTOOL) synth $(DARK) --preset dark --force
	$(RAWTOOL) ingest $(DARK)
	$(RAWTOOL) poses $(DARK)
	$(RAWTOOL) bounds $(DARK)
	$(RAWTOOL) train $(DARK) --time-budget $(TRAIN_BUDGET) --epsilon 1e-2
	$(RAWTOOL) train $(DARK) --time-budget $(TRAIN_BUDGET) --mode ldr
	$(RAWTOOL) eval $(DARK)
	$(RAWTOOL) report $(DARK)
	$(RAWTOOL) report $(DARK) --mode ldr
	$(RAWTOOL) status $(DARK)

## Every scene folder under $(SCENES) (those holding raw/ or images/): what is not done yet, on
## a local process pool; BATCH_ARGS: more `rawtool batch` options (e.g. --jobs 2 --executor ray
## --train.time-budget 300).
batch: setup
	$(RAWTOOL) batch $(SCENES) $(BATCH_ARGS)

## The supplement's Table 3 for every scene folder under $(SCENES) (SCENES=DIR): camera,
## images, size, shutter speeds, ISO, capture time, registered views, bounds, training, PSNR.
scene-index: setup
	$(PAPER)/scene_index.py $(SCENES)

## §3.3: reweighted L2 and its (ε, p) sweep against the alternative losses, held-out PSNR by time.
losses: setup
	$(PAPER)/losses.py $(FULL_FLAG)

## Table 2 (§5.3): the shutter sweep ∞ … 1/240 on the Lego-like object scene, noisy input vs LDR
## NeRF vs RawNeRF, masked and unmasked PSNR and SSIM (∞, 1/30, 1/240 here; FULL=1: all seven).
table2: setup
	$(PAPER)/table2.py $(FULL_FLAG) $(TABLE2_ARGS)

## §4.4 / Fig. 3: eq. 28 per Bayer channel on a DNG shutter sweep with a planted miscalibration,
## and RawNeRF's learned per-shutter gains against the planted ones (ε = 1e-3 and 1e-2; unweighted frames).
miscalibration: setup
	$(PAPER)/miscalibration.py $(FULL_FLAG)

## §6.2 / Fig. 6: Bayer-masked against demosaicked supervision with hot pixels (colour noise).
fig6: setup
	$(PAPER)/fig6.py $(FULL_FLAG)

## §6.1 / Fig. 5: LDR NeRF on camera JPEGs vs LDR NeRF on our sRGB vs RawNeRF.
fig5: setup
	$(PAPER)/fig5.py $(FULL_FLAG)

## §7: focus pull and aperture sweep from the cached MPI (reuses fig6's trained scene when present).
defocus-figure: setup
	$(PAPER)/defocus_figure.py $(FULL_FLAG)

## Every paper target above, one after another (about 2 hours on 2 CPU cores), then the scene
## index of the scenes they made.
paper: losses table2 miscalibration fig6 fig5 defocus-figure
	$(PAPER)/scene_index.py $(ROOT)/results/*

## The test suite (CI runs exactly this).
test: setup
	cd $(ROOT) && $(PY) -m pytest -q tests

bench: setup
	cd $(ROOT) && $(PY) benchmarks/tonemap_speed.py

clean-demo:
	rm -rf $(DEMO)
