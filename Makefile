# EVIE ground-effect stack. `make demo` and `make test` each set everything up by themselves.
SHELL := /bin/bash
ENV := source scripts/env.sh &&
PYTEST_ARGS ?=

.PHONY: setup test test-fast test-load demo lint bench clean

setup:
	@bash scripts/setup.sh

# Both cores: each pytest-xdist worker is its own session with its own ROS_DOMAIN_ID, and a
# test marked solo (it asserts wall-clock timing) runs with no other beside it (conftest.py).
# --dist loadfile keeps a file on one worker, so its module fixtures are built once.
# One BLAS thread: the matrices here are small and the machine has 2 cores; threads only
# oversubscribe (the estimator tests take 38 s threaded, 5 s single-threaded under load).
PYTEST := OPENBLAS_NUM_THREADS=1 python -m pytest -n 2 --dist loadfile

test: setup
	@$(ENV) $(PYTEST) $(PYTEST_ARGS)

test-fast: setup
	@# Every package test and the integration tests not marked slow (pytest.mark.slow).
	@$(ENV) $(PYTEST) -m "not slow" $(PYTEST_ARGS)

test-load: setup
	@# The whole suite again with two busy CPU loops beside it, started and stopped here.
	@bash scripts/with_load.sh $(MAKE) --no-print-directory test

demo: setup
	@$(ENV) python scripts/demo.py

lint: setup
	@$(ENV) ruff check .

bench: setup
	@$(ENV) for b in benchmarks/bench_*.py; do echo "== $$b"; python "$$b" || exit 1; done

clean:
	rm -rf ros2_ws/build ros2_ws/install ros2_ws/log out
