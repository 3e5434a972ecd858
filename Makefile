# edgeq developer commands. `make setup` then `make test` on a fresh clone.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: setup test test-fast lint bench info clean trt-surfaces

setup:  ## create .venv and install edgeq with the tools, simulator, OpenVINO and dev extras (exact builds: constraints.txt)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --disable-pip-version-check -q -c constraints.txt -e ".[tools,sim,openvino,dev]"

test:  ## the whole test suite (< 10 min on 2 cores)
	$(BIN)/python -m pytest -q

test-fast:  ## skip tests marked slow
	$(BIN)/python -m pytest -q -m "not slow"

lint:  ## ruff, and Python 3.8 compatibility of the runtime path (what runs on a Jetson)
	$(BIN)/ruff check edgeq tests
	$(BIN)/python -m pytest -q tests/test_py38.py

bench:  ## headline comparison: FCN 160-4L torch / ORT fp32 / ORT int8 / OpenVINO int8, then the VPG loop (slow)
	$(BIN)/edgeq bench --arch fcn-160-4l --backend torch,ort-fp32,ort-int8,openvino,vpg-loop@vpg \
		--steps 50 --warmup 5 --steps-slow 1 --json export/bench.json --plot export/bench.png

info:  ## the paper's Table 1, counted exactly
	$(BIN)/edgeq info --all

trt-surfaces:  ## re-record tests/trt/surfaces/*.json from TensorRT's binding wheels (network, cc); TRT_SOURCES=DIR adds 8.5
	$(BIN)/python tests/trt/record_surfaces.py $(if $(TRT_SOURCES),--sources $(TRT_SOURCES))

clean:
	rm -rf .pytest_cache .ruff_cache build dist *.egg-info
