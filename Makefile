# torchtrack — set-up, demo and tests. Every target creates .venv with the pinned stack when missing.
PY      ?= python3
VENV    ?= .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.torchtrack-installed
DEMO_OUT ?= demo_out

.PHONY: setup demo test lint clean sysdeps

$(STAMP): pyproject.toml requirements.txt
	@$(MAKE) --no-print-directory sysdeps
	@test -x $(VPY) || $(PY) -m venv $(VENV)
	# torch first and exactly pinned, so that no later requirement can pull a CUDA build.
	$(VPY) -m pip install --disable-pip-version-check -q torch==2.13.0
	$(VPY) -m pip install --disable-pip-version-check -q -r requirements.txt
	$(VPY) -m pip install --disable-pip-version-check -q --no-deps -e .
	@touch $(STAMP)

setup: $(STAMP)

# Debian packages for headless EGL rendering (moderngl on Mesa llvmpipe); installed only when missing.
sysdeps:
	@bash scripts/install_sysdeps.sh

demo: $(STAMP)
	$(VPY) scripts/demo.py --out $(DEMO_OUT)

test: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache
	$(VPY) -m pytest -q tests

clean:
	rm -rf $(DEMO_OUT) .pytest_cache
