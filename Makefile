# Both targets set themselves up from nothing: a Python 3.12 venv in .venv and an
# editable install of the package, redone whenever pyproject.toml changes.
PYTHON ?= $(shell command -v python3.12 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test,libero]'
	@# hf-libero pulls opencv-python beside lerobot's opencv-python-headless; both write cv2/.
	@# Reinstalling the headless wheel last leaves one consistent cv2 that needs no GUI libraries.
	$(VENV)/bin/python -m pip install --quiet --no-deps --force-reinstall \
		"opencv-python-headless==$$($(VENV)/bin/python -c 'from importlib.metadata import version; print(version("opencv-python-headless"))')"
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/lerobot-gaussianwam-demo --output_dir=outputs/demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest tests

bench: $(STAMP)
	$(VENV)/bin/python bench/teacher_throughput.py --compile
	$(VENV)/bin/python bench/train_overhead.py
	$(VENV)/bin/python bench/precompute_throughput.py
	$(VENV)/bin/python bench/cache_loading.py
	$(VENV)/bin/python bench/env_throughput.py

clean:
	rm -rf $(VENV) outputs .pytest_cache
