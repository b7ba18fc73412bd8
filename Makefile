# make test: create .venv if missing, install the project with its extras rl, test, lint, cluster and zoo at the
# versions of constraints.txt, run pytest.
# make demo: the same set-up, then the main job (`waiter demo`).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test lint demo bench clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first and pinned: 2.13.0's CPU build lies on this machine's disk
	$(PY) -m pip install -q -c constraints.txt "torch==2.13.0"
	# exact versions from constraints.txt; the extras: rl (torch, SB3), test, lint (ruff), cluster (Ray), zoo (rl-zoo3)
	$(PY) -m pip install -q -c constraints.txt -e ".[test,rl,lint,cluster,zoo]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check .

demo: $(STAMP)
	$(VENV)/bin/waiter demo

bench: $(STAMP)
	failed=""; for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b || failed="$$failed $$b"; done; \
	if [ -n "$$failed" ]; then echo "missed a target or failed:$$failed"; exit 1; fi

clean:
	rm -rf $(VENV) *.egg-info
