# The two commands a newcomer runs: `make render` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: env render test bench gallery references clean

env: $(STAMP)

# native/: the install compiles the native exact core; an edit there rebuilds it.
$(STAMP): pyproject.toml setup.py mi_bezier_llvm.pth $(wildcard native/*.cpp native/*.h native/*.py)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	# Editable installs skip setup.py's build_py hook: place the LLVM start-up hook by hand.
	cp mi_bezier_llvm.pth "$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/"
	touch $(STAMP)

render: $(STAMP)
	$(PY) -m mi_bezier render scenes/showcase.xml -o renders/showcase.png

test: $(STAMP)
	$(PY) -m pytest -n 2 -q tests

bench: $(STAMP)
	$(PY) benchmarks/bench_build.py
	$(PY) benchmarks/bench_intersect.py
	$(PY) benchmarks/bench_exact.py
	$(PY) benchmarks/bench_scale.py
	$(PY) benchmarks/bench_native.py

gallery: $(STAMP)
	$(PY) tools/gallery.py
	$(PY) tools/heatmaps.py

references: $(STAMP)
	$(PY) tests/make_references.py

clean:
	rm -rf $(VENV) tests/_output
