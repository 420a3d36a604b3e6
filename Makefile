# The two commands of the README: `make demo` and `make test`. Each sets up
# the virtual environment first (once; again when pyproject.toml changes).
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= out

.PHONY: setup browser demo paper test test-host mutation clean

setup: $(VENV)/.installed browser

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[plot,plant,sweep,test]'
	touch $@

# The report's test opens its page in a headless Chromium (tests/test_sweep_report.py):
# installed with apt-get where we are root (CI, containers), else a note.
browser:
	@command -v chromium >/dev/null || command -v chromium-browser >/dev/null || \
	if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
		apt-get update -qq && apt-get install -y -qq chromium; \
	else \
		echo "note: no chromium here: install it (Debian: apt-get install chromium) for the report's browser test"; \
	fi

demo: setup
	mkdir -p $(OUT)
	$(BIN)/hil demo --out $(OUT) --json $(OUT)/demo.json

paper: setup
	mkdir -p $(OUT)
	$(BIN)/hil paper --out $(OUT) --json $(OUT)/paper.json

# Host tests, then the tests on real SocketCAN: directly where the kernel has
# vcan0, else in a small VM (tests/vcan/run.sh; ../shared/VCAN.md).
test: setup
	$(BIN)/python -m pytest -q -m "not vcan"
	VENV=$(abspath $(VENV)) tests/vcan/run.sh

test-host: setup
	$(BIN)/python -m pytest -q -m "not vcan"

# Mutation testing of the safety modules (tools/mutation.py; README, "Mutation
# testing"). Not part of make test. One module: make mutation MODULE=hil/control/qp.py
MODULE ?=
mutation: setup
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 $(BIN)/python tools/mutation.py $(MODULE)

clean:
	rm -rf $(VENV) $(OUT) *.egg-info
