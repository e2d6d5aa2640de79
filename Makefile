# Two commands for a new user: `make run` (the embedded default server) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# The set-up compiles no bytecode: Python compiles a module when it is first imported, so
# the thousands of modules of torch and the rest that never are cost nothing
# (docs/benchmarks.md, "Time to ready"). It keeps what it compiled only where
# PYTHONDONTWRITEBYTECODE is unset: our commands unset it, so that every process after the
# first imports torch and the package from bytecode instead of compiling them again (the
# server's training children and the tests' servers are such processes;
# docs/benchmarks.md, "The test suite").
unexport PYTHONDONTWRITEBYTECODE

# uv installs the wheels in parallel, several times faster than pip (docs/benchmarks.md,
# "Time to ready"). It reads no pip configuration, so pip's local wheels (on this machine
# the CPU build of torch) are passed on.
FIND_LINKS ?= $(or $(PIP_FIND_LINKS),$(shell $(PYTHON) -m pip config get global.find-links 2>/dev/null))

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet -c constraints.txt uv
	$(BIN)/uv pip install --quiet --python $(BIN)/python $(addprefix --find-links ,$(FIND_LINKS)) \
		-c constraints.txt -e '.[test,plot,console]'
	touch $(STAMP)

.PHONY: setup run test lint format bench screenshots
setup: $(STAMP)

# Options for the server: make run ARGS="--data-dir /tmp/salat --no-train". `exec` makes the
# server the recipe's process, so that the SIGTERM make forwards reaches the server itself.
ARGS ?=
run: $(STAMP)
	exec $(BIN)/salat serve $(ARGS)

# Test files run on TEST_JOBS worker processes (pytest-xdist), each file on one worker, so
# that a file's module-scoped servers start once; TEST_JOBS=0 runs them in this process.
TEST_JOBS ?= 2
test: lint
	$(BIN)/python -m pytest -n $(TEST_JOBS) --dist loadfile

# The console's screenshots in docs/img, taken by its browser tests (a test run writes them
# to a temporary folder instead).
screenshots: $(STAMP)
	SALAT_SCREENSHOTS=$(CURDIR)/docs/img $(BIN)/python -m pytest tests/console/test_console.py

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: $(STAMP)
	$(BIN)/salat bench docker --out out/bench
