# edgeq developer commands. `make setup` then `make test` on a fresh clone.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin

.PHONY: setup setup-ros test test-fast lint bench info clean trt-surfaces

setup:  ## create .venv and install edgeq with the tools, simulator, OpenVINO, sweep (Ray), ROS bag/MCAP/RealSense and dev extras (exact builds: constraints.txt)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --disable-pip-version-check -q -c constraints.txt -e ".[tools,sim,openvino,sweep,ros,dev]"

setup-ros: setup  ## as root: Debian's ROS 1 (ros-core, rospy, msgs, tf2) + libusb; .venv sees it via a .pth after its own packages (its numpy wins)
	apt-get update -q
	DEBIAN_FRONTEND=noninteractive apt-get install -y -q ros-core python3-rospy python3-sensor-msgs python3-geometry-msgs python3-std-msgs python3-tf2-ros python3-visualization-msgs libusb-1.0-0
	dirname "$$(dirname "$$(dpkg -L python3-rospy | grep '/rospy/__init__.py$$')")" > "$$($(BIN)/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/edgeq-ros1.pth"
	$(BIN)/python -c "import rospy, numpy, tf2_ros; assert 'dist-packages' not in numpy.__file__; print('rospy', rospy.__file__, '| numpy', numpy.__file__)"

test:  ## the whole test suite, every test CI runs; its time per CPU and its slowest tests: docs/testing.md
	$(BIN)/python -m pytest -q --durations=25

test-fast:  ## the edit-test loop: skips the tests marked slow (docs/testing.md)
	$(BIN)/python -m pytest -q -m "not slow"

lint:  ## ruff, and Python 3.8 compatibility of the runtime path (what runs on a Jetson)
	$(BIN)/ruff check edgeq tests
	$(BIN)/ruff format --check edgeq tests
	$(BIN)/python -m pytest -q tests/test_py38.py

bench: export/fcn-160-4l.int8.onnx export/fcn-160-4l.u8.onnx  ## the shipped FCN 160-4L: edgeq INT8 vs torch fp32/bf16, ORT fp32, the VPG loop, the int8 peak; quiet and with 1 competitor (~3 min quiet)
	$(BIN)/edgeq bench edgeq/zoo/fcn-160-4l.pt --peers \
		--backend openvino@export/fcn-160-4l.u8.onnx,openvino@export/fcn-160-4l.int8.onnx,ort-int8@export/fcn-160-4l.u8.onnx,ort-int8@export/fcn-160-4l.int8.onnx \
		--steps 60 --per-round 3 --warmup 10 --steps-slow 1 --load 1 --json export/bench.json --plot export/bench.png

.PHONY: wheel
wheel:  ## the robot's wheel into dist/ (pip install dist/edgeq-*.whl there): built offline from a clean copy of the sources, as tests/test_robot_install.py does
	rm -rf build/wheel-src && mkdir -p build/wheel-src dist
	$(BIN)/python -c "import shutil; shutil.copytree('edgeq', 'build/wheel-src/edgeq', ignore=shutil.ignore_patterns('__pycache__', '*.pyc'))"
	cp pyproject.toml README.md build/wheel-src/
	$(BIN)/python -m pip wheel --no-deps --no-build-isolation --no-index --disable-pip-version-check -q -w dist build/wheel-src
	rm -rf build/wheel-src
	@ls -l dist/edgeq-*.whl

export/fcn-160-4l.onnx: edgeq/zoo/fcn-160-4l.pt
	$(BIN)/edgeq export $< -o $@

export/fcn-160-4l.int8.onnx: export/fcn-160-4l.onnx
	$(BIN)/edgeq calibrate $< --images 64 -o $@

export/fcn-160-4l.u8.onnx: export/fcn-160-4l.onnx
	$(BIN)/edgeq calibrate $< --images 64 --target cpu -o $@

info:  ## the paper's Table 1, counted exactly
	$(BIN)/edgeq info --all

trt-surfaces:  ## re-record tests/trt/surfaces/*.json from TensorRT's binding wheels (network, cc); TRT_SOURCES=DIR adds 8.5
	$(BIN)/python tests/trt/record_surfaces.py $(if $(TRT_SOURCES),--sources $(TRT_SOURCES))

clean:
	rm -rf .pytest_cache .ruff_cache build dist *.egg-info
