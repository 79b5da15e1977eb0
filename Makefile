# Fresh-machine entry points: `make demo` (the whole node graph on the simulated walker) and
# `make test`. Both create .venv and install the package with the ROS 2 Jazzy wheels first.
VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
OUT ?= out

.PHONY: setup demo sim test bench lint clean

setup: $(VENV)/.installed

$(VENV)/.installed: setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[ros,test,sim]'
	touch $@

demo: setup
	rm -rf $(OUT)/demo_bag
	$(VENV)/bin/iwalker demo --plot $(OUT)/demo --bag $(OUT)/demo_bag

sim: setup
	$(VENV)/bin/iwalker sim --plot $(OUT)/sim

test: setup
	$(PY) -m pytest -q test

bench: setup
	$(VENV)/bin/iwalker bench

clean:
	rm -rf $(VENV) build install log $(OUT)
