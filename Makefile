# Neural BTF pipeline: synth -> train -> export -> infer -> bench, per material and profile.
# Each stage skips itself when its inputs, config sections and code are unchanged (see pipeline/stage.py).
MATERIAL ?= leather
PROFILE  ?= default
PY       := .venv/bin/python
# EXECUTOR=ray runs synth's renders (and MATERIALS' pipelines) on Ray (docs/cluster.md).
SETS     := $(strip $(if $(SET),$(foreach s,$(SET),--set $(s))) $(if $(EXECUTOR),--set pipeline.executor=$(EXECUTOR)))
ARGS     := $(strip --material $(MATERIAL) --profile $(PROFILE) $(SETS) $(if $(RUN),--run $(RUN)))
READY    := .venv/.ready
# Output root: BTF_BUILD=/elsewhere moves every output (and what make clean removes).
BUILD    := $(or $(BTF_BUILD),build)
# FORCE=1 redoes, from nothing, the stages named on the command line (every stage for all).
FORCED    = $(if $(and $(filter 1 yes true,$(FORCE)),$(filter $@ all,$(MAKECMDGOALS))),--force)

.DEFAULT_GOAL := help
.PHONY: help setup names import import-bench ray-bench renderers-bench render scene synth train export infer bench report synthesize stress all smoke test cuda gpu-check benchmarks sweep accuracy kernel-ab readme-tables mirror verify clean gpu-check-dry

# A stage's target fails with a message until its module exists.
define stage
	@if [ ! -f $(1)/__main__.py ] && [ ! -f $(subst .,/,$(1)).py ]; then \
	  echo "make: stage '$(1)' is not implemented yet ($(1) missing)"; exit 1; fi
	$(strip $(PY) -m $(1) $(ARGS) $(FORCED) $(2))
endef

help: ## list the targets
	@echo "Neural BTF pipeline. Variables: MATERIAL=$(MATERIAL) PROFILE=$(PROFILE) (smoke|default|paper)"
	@echo "  SET='key=value ...' overrides settings; RUN=name keeps a run's outputs apart ($(BUILD)/runs/name/);"
	@echo "  FORCE=1 redoes the named stages from nothing; BTF_BUILD=dir moves every output (now $(BUILD))."
	@grep -hE '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/^([a-z-]+):.*## (.*)/  make \1\t\2/' | expand -t 22

$(READY): requirements.txt requirements-ray.txt requirements-blender.txt requirements-btfx.txt pipeline/setup.sh pyproject.toml
	bash pipeline/setup.sh

setup: ## create .venv, install pinned packages (and libllvm19 as root), build native code
	bash pipeline/setup.sh

# MATERIAL, PROFILE and SET are checked once before any target that uses them: an unknown name
# stops make with one line (and a "did you mean").
names: $(READY)
	@$(strip $(PY) -m pipeline.config --material $(MATERIAL) --profile $(PROFILE) $(SETS))

synth: names ## render the BTF dataset of MATERIAL (EXR + manifest + packed cache)
	$(call stage,synth)

# The imported material is named by MATERIAL when given on the command line, else by the file.
import: $(READY) ## import a measured BTF as a material: BTF=file.btf (UBO2014) or BTF=folder (EXRs + pairs.csv/json)
	@if [ -z "$(BTF)" ]; then echo "make import needs BTF=path: a UBO2014 .btf file, or a folder of EXR images with pairs.csv or pairs.json (docs/measured.md)" >&2; exit 2; fi
	$(PY) -m synth.import_btf "$(BTF)" $(if $(filter command line environment,$(origin MATERIAL)),--material $(MATERIAL)) \
	  --profile $(PROFILE) --build-dir $(BUILD) $(if $(SET),$(foreach s,$(SET),--set $(s))) $(IMPORT_ARGS) $(FORCED)

train: synth ## quantization-aware training of the triple-plane model
	$(call stage,train)

export: train ## export int8 weights, fp32 planes, scales and quant_params.h
	$(call stage,train.export)

infer: export ## predict the held-out pairs with the emulator (or the CUDA kernel on a GPU)
	$(call stage,infer_cuda)

bench: infer ## PSNR/SSIM/FLIP and timings of every backend, tables, plots, report
	$(call stage,bench)

# MATERIALS="a b c": every material's whole pipeline, one after the other or as Ray tasks.
ifneq ($(strip $(MATERIALS)),)
all: $(READY)
	$(PY) -m pipeline.fanout --materials "$(MATERIALS)" --profile $(PROFILE) --build-dir $(BUILD) $(SETS)
else
all: bench ## the whole pipeline for MATERIAL and PROFILE (MATERIALS="a b": several, EXECUTOR=ray: on Ray)
endif

report: names ## summary report across all materials run in PROFILE
	$(call stage,bench.report)

render: export ## the neural material on a patch and a cylinder, untraced and shell-traced, against Mitsuba (docs/shell.md)
	$(call stage,bench.render)

scene: export ## the material in a Mitsuba scene (neural_btf plugin) against the procedural material (docs/mitsuba.md)
	$(call stage,bench.scene)

synthesize: export ## U tiled and synthesized (identity, steep, synthesis.curve): images, statistics, cost
	$(call stage,bench.synthesize)

stress: export ## numerical stability suite (exits non-zero on a failed case)
	$(call stage,bench.stress)

smoke: ## every stage for real on the tiny 2x2x2x2 profile: the pipeline, synthesize, render, stress, scene, report
	@if [ "$(origin PROFILE)" = "command line" ] && [ "$(PROFILE)" != smoke ]; then \
	  echo "make smoke runs PROFILE=smoke; for PROFILE=$(PROFILE) run make all PROFILE=$(PROFILE)" >&2; exit 2; fi
	$(MAKE) all synthesize render stress scene report PROFILE=smoke MATERIAL=$(MATERIAL)

cuda: $(READY) ## build the CUDA kernels, their host program and the shell tracer with nvcc (sm_80, sm_89, sm_90)
	$(PY) -m infer_cuda.build cuda

gpu-check: $(READY) ## on a machine with an NVIDIA GPU: kernel vs emulator and shell tracer bytes, timings
	bash infer_cuda/gpu_check.sh

gpu-check-dry: $(READY) ## no GPU: gpu_check.sh's comparisons through the CUDA programs' --host mode (the kernels' code on the CPU)
	bash infer_cuda/gpu_check.sh --host --out $(BUILD)/benchmarks/gpu_check_host.json

benchmarks: synth ## renderer, training and inference benchmarks (JSON and Markdown tables in build/benchmarks/)
	$(PY) -m bench.synth_bench --profile $(PROFILE) --material $(MATERIAL) --build-dir $(BUILD)
	$(PY) -m bench.train_bench --profile $(PROFILE) --material $(MATERIAL) --build-dir $(BUILD)
	$(PY) -m bench.infer_bench --profile $(PROFILE) --material $(MATERIAL) --build-dir $(BUILD)

renderers-bench: $(READY) ## Cycles against Mitsuba: agreement, the materials, time and quality (build/benchmarks/renderers.json)
	$(PY) -m bench.renderers --profile $(PROFILE) --build-dir $(BUILD)

import-bench: $(READY) ## a UBO2014-size .btf (151×151 pairs, 400²) through make import: time, memory, disk, kill -9 and resume (build/benchmarks/import.json; about 25 min, 22 GB of scratch)
	$(PY) -m bench.import_bench --build-dir $(BUILD) $(if $(RANK),--rank $(RANK))

ray-bench: $(READY) ## two material pipelines through Ray against one after the other (build/benchmarks/ray.json)
	$(PY) -m bench.ray_bench --profile $(if $(filter command line,$(origin PROFILE)),$(PROFILE),smoke) --build-dir $(BUILD)

sweep: names ## study of time, bytes and error over the model's shape and budget (sweep.points in config.yaml)
	$(strip $(PY) -m bench.sweep --material $(MATERIAL) --profile $(PROFILE) --build-dir $(BUILD) $(if $(SET),$(foreach s,$(SET),--set $(s))))

accuracy: names ## every material's pipeline, fp32 twin, baselines, diagnosis (build/benchmarks/accuracy.json)
	$(PY) -m bench.accuracy --profile $(PROFILE)

kernel-ab: $(READY) ## the compiled emulator against an earlier commit's, side by side (AGAINST=commit; build/benchmarks/kernel_ab.json)
	@if [ -z "$(AGAINST)" ]; then echo "make kernel-ab needs AGAINST=<commit>, e.g. make kernel-ab AGAINST=HEAD~1" >&2; exit 2; fi
	$(PY) -m bench.kernel_ab --against $(AGAINST) --build-dir $(BUILD)

readme-tables: $(READY) ## write the README's accuracy, inference and sweep tables from the JSON of make accuracy, benchmarks, sweep
	$(PY) -m bench.readme_tables --build-dir $(BUILD)

mirror: names ## near-mirror diagnosis: the lobe's width against the grid's spacing (bench/mirror.md)
	$(PY) -m bench.mirror --material $(MATERIAL) --profile $(PROFILE) --build-dir $(BUILD)

# The suite's tests are mostly single-threaded subprocess pipelines: two pytest-xdist workers
# keep both cores busy. A test file runs whole on one worker (its module fixtures, Ray clusters
# and kill tests stay together); the smoke build is made once and shared (tests/conftest.py).
TEST_WORKERS ?= 2
test: $(READY) ## run the test suite (TEST_WORKERS=1: in one process)
	$(strip $(PY) -m pytest -q $(if $(filter-out 0 1,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadfile) tests)

verify: names ## hash every output of MATERIAL's stages again against their stamps (bit rot)
	$(strip $(PY) -m pipeline.verify --material $(MATERIAL) --profile $(PROFILE) --build-dir $(BUILD) $(if $(RUN),--run $(RUN)))

clean: ## remove build outputs (BTF_BUILD when set; keeps .venv)
	rm -rf -- "$(BUILD)"
