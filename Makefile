# Fresh machine: `make demo` (set up + main job) or `make test` (set up + tests). Both idempotent.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-all lint bench bench-report bench-trust bench-gpu checkpoints checkpoints-smoke clean

lint: $(STAMP)
	$(BIN)/ruff check .

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/v2i demo --out demo_out

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ''

# Both shipped checkpoints from nothing (resumable: run it again after a kill); README states its time.
checkpoints: $(STAMP)
	$(BIN)/v2i recipe recipes/tiny.yaml

# The same recipe on small datasets at a few steps per stage (about 2 minutes), into runs/.
checkpoints-smoke: $(STAMP)
	$(BIN)/v2i recipe recipes/tiny.yaml --smoke --out runs/recipe-smoke/tiny

# Every benchmark, on the CPU, then docs/BENCHMARKS.md and its plots (benchmarks/run.py; each step
# records its numbers in benchmarks/results/ and its time in bench_run.json; about 3 hours on 2
# cores, the paper tables' training included). `python -m benchmarks.run --only STEP ...` reruns some.
bench: $(STAMP) data/tiny/index.json
	$(BIN)/python -m benchmarks.run

# docs/BENCHMARKS.md from the recorded results alone (seconds).
bench-report: $(STAMP)
	$(BIN)/python -m benchmarks.report

# Trust and faults alone (about 15 minutes): the fuzz run, the signed message path, and the attacks
# and faults over real processes (benchmarks/results/fuzz.json, signing.json, trust.json).
bench-trust: $(STAMP)
	$(BIN)/python -m benchmarks.bench_fuzz
	$(BIN)/python -m benchmarks.bench_signing
	$(BIN)/python -m benchmarks.bench_trust

# The benchmarks' validation set: the tiny preset, seed 0 (8 intersections no training set holds).
data/tiny/index.json: $(STAMP)
	$(BIN)/v2i dataset generate data/tiny --preset tiny --overwrite

# On a machine with a CUDA GPU (about 5 minutes): paper-r18 and tiny FPS, and the attention
# comparison, recorded as benchmarks/results/fps_gpu.json and attention_gpu.json.
bench-gpu: $(STAMP)
	$(BIN)/python -m benchmarks.bench_fps --device cuda --presets tiny paper-r18 --iters 50 --precisions fp32 bf16
	$(BIN)/python -m benchmarks.bench_attention --device cuda --repeats 20

clean:
	rm -rf demo_out .pytest_cache
