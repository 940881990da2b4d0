# The two commands of the README: `make demo` (the main job) and `make test` (the whole suite).
# Both create .venv in this checkout when it is missing.
VENV := .venv
PYTHON := $(VENV)/bin/python
INSTALLED := $(VENV)/.installed
# This machine keeps these torch builds on disk; elsewhere set TORCH_SPEC (e.g. TORCH_SPEC=torch).
TORCH_SPEC ?= torch==2.14.1 torchvision==0.29.1
EXTRAS ?= ros,learn,mediapipe,dev,bench,onnx
# The tested set of versions `make venv` installs; `make lock` refreshes it on purpose. Torch and
# its CUDA wheels are TORCH_SPEC's, tf2_msgs is built here: neither is in the file.
LOCK := constraints.txt
LOCK_EXCLUDES := ^(torch|torchvision|triton|nvidia-|cuda-|tf2.msgs)
# The main job: real footage (Pose2Sim's demo, 4 cameras) with the real BlazePose detector,
# scored against the rig's Qualisys calibration by the pipeline itself (epipose eval's code, the
# same figures `epipose eval OUT` prints). `make demo-synthetic`: the rendered demo bag.
DEMO_BAG ?= bags/real.mcap
DEMO_REFERENCE ?= bags/real_Calib.qca.txt
DEMO_OUT ?= out/demo
# More pipeline options for the demo, e.g. DEMO_OPTIONS="--train-steps 4000" (quicker, a weaker
# lifter than the default 28000 steps).
DEMO_OPTIONS ?=
SYNTHETIC_BAG ?= bags/demo.mcap
SYNTHETIC_OUT ?= out/demo_synthetic

.PHONY: demo demo-synthetic test venv lock clean

venv: $(INSTALLED)

$(INSTALLED): setup.py setup.cfg $(LOCK) tools/install_ros_layout.py
	test -x $(PYTHON) || python3 -m venv $(VENV)
	$(PYTHON) -m pip install --quiet --upgrade pip
	$(PYTHON) -m pip install --quiet $(TORCH_SPEC)
	$(PYTHON) -m pip install --quiet -c $(LOCK) -e '.[$(EXTRAS)]'
	$(PYTHON) tools/build_interfaces.py  # tf2_msgs: no wheel on PyPI (see the script)
	$(PYTHON) tools/install_ros_layout.py  # where ros2 run / ros2 launch look (see the script)
	touch $(INSTALLED)

demo: $(INSTALLED)
	mkdir -p $(DEMO_OUT)
	$(VENV)/bin/epipose pipeline $(DEMO_BAG) --out $(DEMO_OUT)/pipeline.mcap --detector mediapipe --calibration-out $(DEMO_OUT)/calibration.json --reference-calibration $(DEMO_REFERENCE) --joints limbs12 --eval-dir $(DEMO_OUT)/eval $(DEMO_OPTIONS)

demo-synthetic: $(INSTALLED)
	mkdir -p $(SYNTHETIC_OUT)
	$(VENV)/bin/epipose pipeline $(SYNTHETIC_BAG) --out $(SYNTHETIC_OUT)/pipeline.mcap --calibration-out $(SYNTHETIC_OUT)/calibration.json --eval-dir $(SYNTHETIC_OUT)/eval

# Two pytest-xdist workers, each taking whole files (a module's fixtures run once): many tests
# wait on DDS and subprocesses, so two at a time finish sooner even on two cores. Files go out in
# collection order, which tests/conftest.py starts with the longest (xdist's own reorder is by
# number of tests, which put the 3-test, minute-long test_gpu_script.py last).
test: $(INSTALLED)
	$(PYTHON) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder

# A fresh venv from setup.py's open ranges, then its versions into $(LOCK): run it on purpose,
# then `make test`, and commit the file with what changed.
lock:
	rm -rf .venv-lock
	python3 -m venv .venv-lock
	.venv-lock/bin/python -m pip install --quiet --upgrade pip
	.venv-lock/bin/python -m pip install --quiet $(TORCH_SPEC)
	.venv-lock/bin/python -m pip install --quiet -e '.[$(EXTRAS)]'
	.venv-lock/bin/python -m pip check
	{ echo "# The tested set of versions make venv installs (make lock refreshes it; see the Makefile)."; \
	  .venv-lock/bin/python -m pip freeze --exclude-editable | grep -v -E '$(LOCK_EXCLUDES)'; } > $(LOCK)
	rm -rf .venv-lock

clean:
	rm -rf $(VENV) out build *.egg-info
