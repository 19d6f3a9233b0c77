# Two commands do everything: `make demo` and `make test`.
PYTHON ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python

.PHONY: setup demo test bench reference notebooks lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml .ci/setup.sh
	bash .ci/setup.sh
	@touch $(STAMP)

demo: setup
	$(VENV)/bin/rtfit demo --out out

test: setup
	$(PY) -m pytest -n 2 --dist loadfile

bench: setup
	$(VENV)/bin/rtfit bench

reference: setup
	$(PY) -m rtfit.reference --regenerate

# run the notebooks at full size and store them with their outputs
notebooks: setup
	$(PY) tests/test_notebooks.py

lint: setup
	$(VENV)/bin/ruff check rtfit tests

clean:
	rm -rf $(VENV) out build
