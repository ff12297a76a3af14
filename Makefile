# One-command entry points; see README.md.
PY := .venv/bin/python
export OMP_NUM_THREADS ?= 1

.PHONY: setup demo test lint bench
setup:
	@bash scripts/setup.sh

demo: setup
	$(PY) -m hifvla_ms.demo

test: setup
	$(PY) -m pytest -q

lint: setup
	.venv/bin/ruff check . && .venv/bin/ruff format --check .

bench: setup
	$(PY) benchmarks/env_throughput.py
