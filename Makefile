# Quick start: `make demo` (sets up .venv and runs the demo), `make test` (sets up and runs the tests).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# constraints.txt: the exact library versions the results were measured with (closed-loop
# trajectories change with them)
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -c constraints.txt -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

# the closed-loop demo: ContourDiff (shipped checkpoint) + MPC drives a left turn in highway-env
demo: $(STAMP)
	$(BIN)/python -m closed_loop.run --command turn_left --seed 9001 --video out/demo_turn_left.mp4 --json out/demo_turn_left.json
	@echo "video: out/demo_turn_left.mp4, summary: out/demo_turn_left.json"

# a small expert data collection with the paper's labels, and a picture of them
demo-data: $(STAMP)
	$(BIN)/python -m closed_loop.collect --out out/demo_data --episodes 6 --seed 1000 --workers 2
	$(BIN)/python -m perception.viz --data out/demo_data --out out/demo_grid.png
	@echo "overlay grid written to out/demo_grid.png"

test: $(STAMP)
	$(BIN)/python -m pytest

.PHONY: setup demo demo-data test
