# Two entry points for a fresh clone: `make demo` and `make test`.
# Both create a private virtual environment in .venv on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean vendor

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/mcubed demo --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_pipeline.py

# three.js for the HTML report, copied from web/node_modules (npm ci --prefix web)
# into the package and committed, so that `make demo` and the report need no npm.
VENDOR := src/mcubed/report/vendor
THREE := web/node_modules/three
vendor:
	cp $(THREE)/build/three.core.js $(THREE)/build/three.module.js $(THREE)/examples/jsm/controls/OrbitControls.js $(VENDOR)/
	cp $(THREE)/LICENSE $(VENDOR)/LICENSE-three
	node -p "require('./$(THREE)/package.json').version" > $(VENDOR)/VERSION-three

clean:
	rm -rf $(VENV) out build *.egg-info src/*.egg-info
