# Two commands do everything: `make demo` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test unit notebooks lab clean-venv

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,deploy]'
	$(PY) -m ipykernel install --sys-prefix --name python3 --display-name "Python 3 (vdepth)" >/dev/null
	touch $(STAMP)

## make demo: prepare data, train the CPU preset, evaluate, write runs/demo/report.md
demo: $(STAMP)
	$(VENV)/bin/vdepth demo --out runs/demo $(DEMO_ARGS)

## make test: unit and integration tests, then every notebook under nbval
test: unit notebooks

unit: $(STAMP)
	$(PY) -m pytest -q tests

notebooks: $(STAMP)
	cd notebooks && ../$(PY) -m pytest -q -p no:cacheprovider --nbval-lax --nbval-current-env \
	  --nbval-sanitize-with nbval_sanitize.cfg --nbval-cell-timeout=600 *.ipynb

## make lab: JupyterLab on notebooks/
lab: $(STAMP)
	$(VENV)/bin/jupyter lab --notebook-dir=notebooks

clean-venv:
	rm -rf $(VENV)
