# Set-up is part of every target: scripts/bootstrap.sh builds .venv once (idempotent, seconds when done).
PY := .venv/bin/python
PYTEST_ARGS ?=

.PHONY: setup demo test test-slow bench clean

setup:
	@bash scripts/bootstrap.sh

demo: setup
	$(PY) train.py experiment=demo

test: setup
	$(PY) -m pytest -m "not slow" -q $(PYTEST_ARGS)

test-slow: setup
	$(PY) -m pytest -m slow -q $(PYTEST_ARGS)

bench: setup
	$(PY) bench/bench_generation.py
	$(PY) bench/bench_meta.py
	OMP_NUM_THREADS=1 $(PY) bench/bench_ppo_reward.py --steps 36864 --n-envs 1 --repeats 1 --batching rollout --embed-ahead process_renders

clean:
	rm -rf logs outputs .pytest_cache
