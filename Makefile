# Neural BTF pipeline: synth -> train -> export -> infer -> bench, per material and profile.
# Each stage skips itself when its inputs, config sections and code are unchanged (see pipeline/stage.py).
MATERIAL ?= leather
PROFILE  ?= default
PY       := .venv/bin/python
ARGS     := --material $(MATERIAL) --profile $(PROFILE) $(if $(SET),$(foreach s,$(SET),--set $(s)))
READY    := .venv/.ready

.DEFAULT_GOAL := help
.PHONY: help setup synth train export infer bench report stress all smoke test cuda gpu-check benchmarks accuracy clean

# A stage's target fails with a message until its module exists.
define stage
	@if [ ! -f $(1)/__main__.py ] && [ ! -f $(subst .,/,$(1)).py ]; then \
	  echo "make: stage '$(1)' is not implemented yet ($(1) missing)"; exit 1; fi
	$(PY) -m $(1) $(ARGS) $(2)
endef

help: ## list the targets
	@echo "Neural BTF pipeline. Variables: MATERIAL=$(MATERIAL) PROFILE=$(PROFILE) (smoke|default|paper) SET='key=value ...'"
	@grep -hE '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/^([a-z-]+):.*## (.*)/  make \1\t\2/' | expand -t 22

$(READY): requirements.txt pipeline/setup.sh
	bash pipeline/setup.sh

setup: ## create .venv, install pinned packages (and libllvm19 as root), build native code
	bash pipeline/setup.sh

synth: $(READY) ## render the BTF dataset of MATERIAL (EXR + manifest + packed cache)
	$(call stage,synth)

train: synth ## quantization-aware training of the triple-plane model
	$(call stage,train)

export: train ## export int8 weights, fp32 planes, scales and quant_params.h
	$(call stage,train.export)

infer: export ## predict the held-out pairs with the emulator (or the CUDA kernel on a GPU)
	$(call stage,infer_cuda)

bench: infer ## PSNR/SSIM/FLIP and timings of every backend, tables, plots, report
	$(call stage,bench)

all: bench ## the whole pipeline for MATERIAL and PROFILE

report: $(READY) ## summary report across all materials run in PROFILE
	$(call stage,bench.report)

stress: export ## numerical stability suite (exits non-zero on a failed case)
	$(call stage,bench.stress)

smoke: ## every stage for real on the tiny 2x2x2x2 profile
	$(MAKE) all PROFILE=smoke MATERIAL=$(MATERIAL)

cuda: $(READY) ## build the dp4a CUDA kernel and host program with nvcc (sm_80, sm_89, sm_90)
	$(PY) -m infer_cuda.build cuda

gpu-check: $(READY) ## on a machine with an NVIDIA GPU: kernel vs emulator bytes, frame timings
	bash infer_cuda/gpu_check.sh

benchmarks: $(READY) ## renderer, training and inference benchmarks (JSON in build/benchmarks/)
	$(PY) -m bench.synth_bench --profile $(PROFILE)
	$(PY) -m bench.train_bench --profile $(PROFILE) --material $(MATERIAL)
	$(PY) -m bench.infer_bench

accuracy: $(READY) ## every material's pipeline, fp32 twin, baselines, diagnosis (build/benchmarks/accuracy.json)
	$(PY) -m bench.accuracy --profile $(PROFILE)

test: $(READY) ## run the test suite
	$(PY) -m pytest -q tests

clean: ## remove build outputs (keeps .venv)
	rm -rf build
