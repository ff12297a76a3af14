# One-command entry points; see README.md.
PY := .venv/bin/python
export OMP_NUM_THREADS ?= 1

.PHONY: setup demo test lint bench device-bundle device-bundle-check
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

# cp312 wheels for the GPU device check (scripts/device_check.sh) in .devbundle/; see scripts/device_bundle.py
device-bundle: setup
	$(PY) scripts/device_bundle.py build

# proves .devbundle/ complete offline: pip dry-run of its closure + an import scan of hifvla_ms
device-bundle-check: setup
	$(PY) scripts/device_bundle.py check
