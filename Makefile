# Two commands for a fresh clone: `make book` and `make test`.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: book test unit nbval bench install clean

$(STAMP): requirements.txt pyproject.toml
	@command -v $(PY) >/dev/null 2>&1 || { echo "make: $(PY) not found (set PY=/path/to/python3.11)"; exit 2; }
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -r requirements.txt
	$(BIN)/pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

install: $(STAMP)

# The book, built offline from the committed run records (warnings are errors); where data/results
# holds no records for a page, its notebook makes a small smoke set under _build/smoke/ (labelled so).
# MathJax comes from the npm package, so that the equations render without a network.
MATHJAX := _build/mathjax/node_modules/mathjax/es5/tex-chtml.js
book: $(STAMP)
	@test -f $(MATHJAX) || npm install --silent --no-audit --no-fund --no-package-lock --fetch-retries=1 --fetch-timeout=30000 --prefix _build/mathjax mathjax@3.2.2 \
	  || echo "make: npm unavailable: the book's equations will load MathJax from its CDN when viewed"
	$(BIN)/jupyter-book build . --all -W -n --keep-going

# Unit tests and the notebooks' nbval checks, in TEST_WORKERS processes (pytest-xdist; the machines here have
# 2 cores). --dist loadfile keeps each test file in one process, so that a file's session fixtures (the book
# built once for test_book.py) are made once; TEST_WORKERS=0 runs them in this process.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

bench: $(STAMP)
	$(BIN)/python benchmarks/bench.py

clean:
	rm -rf _build
