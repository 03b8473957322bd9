# Two set-up commands that work on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# pip on these machines warns once per missing local index folder; keep real messages
QUIET := sed -e '/WARNING: Location .* is ignored/d' 

.PHONY: demo test test-fast bench bench-scale bench-learn bench-remote clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip 2>&1 | $(QUIET)
	$(PY) -m pip install -q -e '.[test]' 2>&1 | $(QUIET)
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/monobev-data demo --out demo_out

test: $(STAMP)
	$(PY) -m pytest

# the edit-test loop: everything but the slow, benchmark, torchrun and S3 tests (make test runs all)
test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow and not bench and not torchrun and not s3"

bench: $(STAMP)
	$(PY) -m pip install -q -e '.[test,bench]' 2>&1 | $(QUIET)
	$(PY) tools/bench/run_all.py --out bench_out

# a million SAV lines to S3 (moto on loopback), local pool and Ray: ~11 min on 2 cores
bench-scale: $(STAMP)
	mkdir -p bench_out
	$(PY) tools/bench/convert_scale.py --json bench_out/scale.json

# does the model learn from pixels? BR-1 pretraining, both stages, held-out metrics: ~30 min on 2 cores
bench-learn: $(STAMP)
	mkdir -p bench_out
	$(PY) tools/bench/learn.py --out bench_out/learn --json bench_out/learn.json

# S3 (moto on loopback behind tools/bench/netproxy.py) against local disk, latency 0/30/100 ms
bench-remote: $(STAMP)
	mkdir -p bench_out
	$(PY) tools/bench/remote_speed.py --json bench_out/remote.json

clean:
	rm -rf demo_out bench_out .pytest_cache
